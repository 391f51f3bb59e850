"""Figures of the friction study (study/friction_figures.py) from tiny real analyses.

Runs on the 8 x 8 triangular crystal (quick; its VAFs along x are damped oscillators, so the
fits succeed): two frictional points with the same k_t/k_n (one lacking eps = 1), one more
k_t/k_n, and the frictionless reference (pols L, T only). The plotted data is compared with
the Datasets, artist by artist (each carries a gid).
"""

from __future__ import annotations

import warnings

import numpy as np
import pytest

from granular_sound.analysis.dataset import analyze_runs
from granular_sound.dynamics.rotations import simulate_frictional
from granular_sound.dynamics.simulation import simulate
from granular_sound.dynamics.waves import Mode
from granular_sound.jamming.crystal import triangular_crystal
from granular_sound.jamming.packing import analyse
from granular_sound.study.friction_figures import (
    FrictionPoint,
    fig_dispersion,
    fig_ioffe_regel,
    fig_phase_speed,
    fig_rotational_dos,
    fig_rotational_vaf,
)

EPS = (0.2, 1.0)
T_MAX = 60.0
LTR = [(n, p, "x") for n in (1, 2) for p in ("L", "T", "R")]


@pytest.fixture(scope="module")
def points(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("friction")
    p = triangular_crystal(8, 8, spacing=0.95)
    st = analyse(p)

    def frictional(kt, etat, eps):
        paths = []
        for e in eps:
            path = tmp / f"kt{kt}_et{etat}_e{e}.nc"
            simulate_frictional(p, st, e, LTR, T_MAX, kt, etat, out=path)
            paths.append(path)
        return analyze_runs(paths)[0]

    a = frictional(0.5, 0.5, EPS)
    b = frictional(0.5, 1.0, EPS[:1])  # lacks eps = 1
    c = frictional(1.0, 0.5, EPS)
    plain = []
    for e in EPS:
        path = tmp / f"plain_e{e}.nc"
        simulate(p, st, e, [Mode(n, pol, "x") for n in (1, 2) for pol in ("L", "T")], T_MAX,
                 progress=False, out=path)
        plain.append(path)
    f = analyze_runs(plain)[0]
    # b: a NaN fit among ok ones and an ok fit switched off, which must not be drawn
    b = b.copy(deep=True)
    ip_t = [str(x) for x in b.pol.values].index("T")
    ip_l = [str(x) for x in b.pol.values].index("L")
    ip_r = [str(x) for x in b.pol.values].index("R")
    assert b.fit_ok.values[0, ip_t, 0] and b.fit_ok.values[0, ip_l, 1]
    b["fit_omega"].values[0, ip_t, 0] = np.nan
    b["fit_ok"].values[0, ip_l, 1] = False
    b["fit_ok"].values[0, ip_r, 1] = False  # (may fail on its own already)
    return [
        FrictionPoint(0.5, 0.5, a, {"v_l": 0.9, "v_t": 0.5}),
        FrictionPoint(0.5, 1.0, b, {"v_l": 0.8, "v_t": 0.45}),
        FrictionPoint(1.0, 0.5, c, {"v_l": 1.1, "v_t": 0.7}),
        FrictionPoint(0.0, 0.0, f, {"v_l": 0.85, "v_t": 0.4}),
    ]


def _lines(fig, prefix):
    """{gid: Line2D} of the figure's lines whose gid starts with ``prefix``."""
    return {str(ln.get_gid()): ln for ax in fig.axes for ln in ax.lines
            if str(ln.get_gid()).startswith(prefix)}


def _sel(pt, e, pol):
    return pt.ds.sel(eps=e, pol=pol)


def _expected(pt, e, pol, name):
    s = _sel(pt, e, pol)
    k, y = s.k.values, s[name].values
    m = s.fit_ok.values & np.isfinite(y) & (y > 0)
    o = np.argsort(k[m])
    return k[m][o], y[m][o]


def _files(stem):
    for ext in ("png", "pdf"):
        f = stem.with_suffix(f".{ext}")
        assert f.is_file() and f.stat().st_size > 1000, f


def test_labels(points):
    assert points[0].label == "k_t/k_n = 0.5, eta_t/eta_n = 0.5"
    assert points[1].label == "k_t/k_n = 0.5, eta_t/eta_n = 1"
    assert points[3].label == "frictionless"
    assert FrictionPoint(0.5, 0, points[0].ds, {}).label == "k_t/k_n = 0.5, eta_t/eta_n = 0"
    with pytest.raises(AttributeError):
        points[0].kt = 2.0  # frozen


def test_dispersion_plots_the_ok_fits(points, tmp_path):
    stem = tmp_path / "disp"
    crystal = {"L": (np.array([0.5, 1.0, 2.0]), np.array([0.4, 0.8, 1.5])),
               "R": (np.array([0.5, 2.0]), np.array([3.0, 3.2])),
               "Q": (np.array([1.0]), np.array([1.0]))}  # not a column: ignored
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        fig = fig_dispersion(points, [0.2, 1.0, 0.5], stem, crystal=crystal)  # 0.5: nowhere
    _files(stem)
    axes = np.array(fig.axes).reshape(2, 3)
    assert all(ax.get_xscale() == ax.get_yscale() == "log" for ax in axes.flat)
    omega, gamma = _lines(fig, "omega|"), _lines(fig, "gamma|")
    want = set()
    for i, pt in enumerate(points):
        for e in (0.2, 1.0, 0.5):
            for col, pol in enumerate(("L", "T", "R")):
                gid = f"p{i}|eps={e:g}|{pol}"
                if e not in pt.ds.eps.values or pol not in pt.ds.pol.values:
                    assert f"omega|{gid}" not in omega and f"gamma|{gid}" not in gamma
                    continue
                for row, (lines, name) in enumerate(((omega, "fit_omega"),
                                                     (gamma, "fit_gamma"))):
                    k, y = _expected(pt, e, pol, name)
                    key = f"{name[4:]}|{gid}"
                    if not len(k):
                        assert key not in lines
                        continue
                    want.add(key)
                    ln = lines[key]
                    assert ln.axes is axes[row, col]
                    np.testing.assert_array_equal(ln.get_xydata(), np.c_[k, y])
    assert want == set(omega) | set(gamma)
    # the frictionless point has no R; b lacks eps = 1; b's NaN and switched-off fits
    assert not [g for g in omega if g.startswith("omega|p3|") and g.endswith("|R")]
    assert not [g for g in omega if g.startswith("omega|p1|eps=1|")]
    b = points[1].ds
    assert len(omega["omega|p1|eps=0.2|T"].get_xdata()) == 1
    assert float(omega["omega|p1|eps=0.2|T"].get_xdata()[0]) == float(b.k[1])
    assert len(omega["omega|p1|eps=0.2|L"].get_xdata()) == 1
    # the T fits of point 0 exactly, and their error bars (half-lengths = fit_omega_err)
    k, y = _expected(points[0], 0.2, "T", "fit_omega")
    assert len(k) == 2
    cont = [c for c in axes[0, 1].containers
            if c.lines[0].get_gid() == "omega|p0|eps=0.2|T"][0]
    segs = cont.lines[2][0].get_segments()
    err = _sel(points[0], 0.2, "T").fit_omega_err.values
    np.testing.assert_allclose([s[1, 1] - s[0, 1] for s in segs], 2 * err, rtol=1e-12)
    # the crystal's reference branches, top row only
    cr = _lines(fig, "crystal|")
    assert set(cr) == {"crystal|L", "crystal|R"}
    assert cr["crystal|L"].axes is axes[0, 0] and cr["crystal|R"].axes is axes[0, 2]
    np.testing.assert_array_equal(cr["crystal|R"].get_xydata(), [[0.5, 3.0], [2.0, 3.2]])
    assert cr["crystal|L"].get_linestyle() == "--" and cr["crystal|L"].get_color() == "k"


def test_phase_speed_is_omega_over_k_over_v0(points, tmp_path):
    stem = tmp_path / "speed"
    fig = fig_phase_speed(points, EPS, stem)
    _files(stem)
    lines = _lines(fig, "speed|")
    assert len(fig.axes) == 2 and all(ax.get_xscale() == "log" for ax in fig.axes)
    n = 0
    for i, pt in enumerate(points):
        for e in EPS:
            for col, (pol, key) in enumerate((("L", "v_l"), ("T", "v_t"))):
                gid = f"speed|p{i}|eps={e:g}|{pol}"
                if e not in pt.ds.eps.values:
                    assert gid not in lines
                    continue
                k, om = _expected(pt, e, pol, "fit_omega")
                if not len(k):
                    assert gid not in lines
                    continue
                ln = lines[gid]
                assert ln.axes is fig.axes[col]
                np.testing.assert_allclose(ln.get_xdata(), k)
                np.testing.assert_allclose(ln.get_ydata(), om / k / pt.v0[key], rtol=1e-12)
                # the Dataset's own phase speed agrees
                s = _sel(pt, e, pol)
                ps = s.phase_speed.values[np.isin(s.k.values, k)]
                np.testing.assert_allclose(ln.get_ydata(), ps / pt.v0[key], rtol=1e-9)
                n += 1
    assert n == len(lines) and n >= 10
    for pol, ax in zip("LT", fig.axes, strict=True):
        unity = [ln for ln in ax.lines if ln.get_gid() == f"unity|{pol}"]
        assert len(unity) == 1 and set(unity[0].get_ydata()) == {1.0}
    # a point without a speed is skipped in that column only
    pts = [FrictionPoint(0.5, 0.5, points[0].ds, {"v_l": 0.9})]
    fig = fig_phase_speed(pts, 0.2, tmp_path / "speed2")
    assert set(_lines(fig, "speed|")) == {"speed|p0|eps=0.2|L"}


def test_ioffe_regel_against_etat(points, tmp_path):
    stem = tmp_path / "ir"
    fig = fig_ioffe_regel(points, stem)
    _files(stem)
    axes = np.array(fig.axes).reshape(2, 3)
    lines = _lines(fig, "ir|")
    n_open = n_filled = 0
    for col, pol in enumerate(("L", "T", "R")):
        for kt in (0.0, 0.5, 1.0):
            for e in EPS:
                mine = [p for p in points if p.kt == kt and e in p.ds.eps.values
                        and pol in p.ds.pol.values]
                mine.sort(key=lambda p: p.etat)
                for row, (qty, var) in enumerate((("k", "k_ir"), ("omega", "omega_ir"))):
                    gid = f"ir|{qty}|{pol}|kt={kt:g}|eps={e:g}"
                    if not mine:
                        assert gid not in lines
                        continue
                    ln = lines[gid]
                    assert ln.axes is axes[row, col]
                    np.testing.assert_array_equal(ln.get_xdata(), [p.etat for p in mine])
                    br = np.array([bool(_sel(p, e, pol).ir_bracketed) for p in mine])
                    y = np.asarray(ln.get_ydata(), dtype=float)
                    want = [float(_sel(p, e, pol)[var]) for p in mine]
                    np.testing.assert_allclose(y[br], np.array(want)[br], rtol=1e-12)
                    op = lines.get(gid + "|open")
                    if (~br).any():
                        np.testing.assert_array_equal(op.get_xdata(),
                                                      np.array([p.etat for p in mine])[~br])
                        assert op.get_markerfacecolor() == "white"
                        n_open += int((~br).sum())
                    else:
                        assert op is None
                    n_filled += int(br.sum())
                    # an open marker sits at the measured bound, a fitted k of the point
                    for p, yy, b in zip(mine, y, br, strict=True):
                        if not b and qty == "k" and np.isfinite(yy):
                            assert yy in p.ds.k.values
    assert n_open and n_filled  # both kinds occur in these runs
    # two etat on the kt = 0.5 line at eps 0.2, one at eps 1 (b lacks it); no frictionless R
    assert list(lines["ir|k|T|kt=0.5|eps=0.2"].get_xdata()) == [0.5, 1.0]
    assert list(lines["ir|k|T|kt=0.5|eps=1"].get_xdata()) == [0.5]
    assert "ir|k|R|kt=0|eps=0.2" not in lines and "ir|k|L|kt=0|eps=0.2" in lines


def test_rotational_vaf_and_its_fit(points, tmp_path):
    stem = tmp_path / "vaf"
    fig = fig_rotational_vaf(points, [0.2, 1.0, 0.5], stem)
    _files(stem)
    assert len(fig.axes) == 3
    vaf, model = _lines(fig, "vaf|"), _lines(fig, "model|")
    assert set(vaf) == {"vaf|p0|eps=0.2|R", "vaf|p1|eps=0.2|R", "vaf|p2|eps=0.2|R",
                        "vaf|p0|eps=1|R", "vaf|p2|eps=1|R"}  # no frictionless, no b at 1
    for gid, ln in vaf.items():
        i, e = int(gid.split("|")[1][1:]), float(gid.split("|")[2][4:])
        s = _sel(points[i], e, "R").isel(k=0)  # default: the smallest k
        assert float(s.k) == points[i].ds.k.min()
        good = np.isfinite(s.vaf.values)
        np.testing.assert_array_equal(ln.get_xdata(), s.time.values[good])
        np.testing.assert_array_equal(ln.get_ydata(), s.vaf.values[good])
        assert ln.get_ydata()[0] == pytest.approx(1.0)
        m = model.get("model|" + gid[4:])
        assert bool(s.fit_ok) == (m is not None)
        if m is not None:
            t = m.get_xdata()
            np.testing.assert_allclose(
                m.get_ydata(), np.exp(-float(s.fit_gamma) * t) * np.cos(float(s.fit_omega) * t),
                rtol=1e-12, atol=1e-15)
            assert m.get_linestyle() == "--"
    # the second k; b's fit there is switched off: its record is drawn, its model is not
    fig = fig_rotational_vaf(points, 0.2, tmp_path / "vaf2", k_target=1.7)
    vaf, model = _lines(fig, "vaf|"), _lines(fig, "model|")
    assert set(vaf) == {"vaf|p0|eps=0.2|R", "vaf|p1|eps=0.2|R", "vaf|p2|eps=0.2|R"}
    np.testing.assert_array_equal(vaf["vaf|p1|eps=0.2|R"].get_ydata(),
                                  _sel(points[1], 0.2, "R").isel(k=1).vaf.values)
    for i, pt in enumerate(points[:3]):
        s = _sel(pt, 0.2, "R").isel(k=1)
        assert bool(s.fit_ok) == (f"model|p{i}|eps=0.2|R" in model)
    assert "model|p1|eps=0.2|R" not in model and model


def test_rotational_vaf_band_is_the_stderr(points, tmp_path):
    ds = points[0].ds.copy(deep=True)
    ip = [str(x) for x in ds.pol.values].index("R")
    ds["vaf_stderr"].values[0, ip, 0] = 0.01 + 0.001 * np.arange(ds.time.size)
    fig = fig_rotational_vaf([FrictionPoint(0.5, 0.5, ds, {})], 0.2, tmp_path / "band")
    band = [c for c in fig.axes[0].collections if c.get_gid() == "band|p0|eps=0.2|R"]
    assert len(band) == 1
    ys = band[0].get_paths()[0].vertices[:, 1]
    c = ds.vaf.values[0, ip, 0]
    s = ds.vaf_stderr.values[0, ip, 0]
    assert ys.max() == pytest.approx((c + s).max()) and ys.min() == pytest.approx((c - s).min())


def test_rotational_dos(tmp_path):
    om = np.linspace(0, 4, 50)
    g1 = np.exp(-((om - 2) ** 2))
    g1 /= np.trapezoid(g1, om)
    g2 = g1.copy()
    g2[3] = np.nan
    stem = tmp_path / "dos"
    fig = fig_rotational_dos([("frictionless", om, g1), ("k_t/k_n = 0.5", om, g2),
                              ("empty", np.array([]), np.array([]))], stem)
    _files(stem)
    lines = _lines(fig, "dos|")
    assert set(lines) == {"dos|0", "dos|1"}
    np.testing.assert_array_equal(lines["dos|0"].get_xydata(), np.c_[om, g1])
    keep = np.arange(50) != 3
    np.testing.assert_array_equal(lines["dos|1"].get_xydata(), np.c_[om[keep], g2[keep]])
    ax = fig.axes[0]
    assert ax.get_xscale() == ax.get_yscale() == "linear"
    assert [t.get_text() for t in ax.get_legend().get_texts()] == ["frictionless",
                                                                    "k_t/k_n = 0.5"]
    with pytest.raises(ValueError, match="omega has 50 values, g 3"):
        fig_rotational_dos([("bad", om, g1[:3])], tmp_path / "bad")
