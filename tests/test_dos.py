"""The vibrational density of states: exact diagonalisation and the kernel polynomial method."""

from __future__ import annotations

import numpy as np
import pytest

from granular_sound.cli.main import main
from granular_sound.io.formats import write_xyz
from granular_sound.jamming.crystal import crystal_matrices, triangular_crystal
from granular_sound.statics.dos import dos, jackson_kernel, kpm_density

SPACING = 0.95


@pytest.fixture(scope="module")
def packing(packing256):
    return packing256


@pytest.fixture(scope="module")
def exact(packing):
    return dos(*packing, method="exact")


@pytest.fixture(scope="module")
def kpm(packing):
    return dos(*packing, method="kpm", moments=256, vectors=64, seed=7)


def _exact_moments(freq: np.ndarray, lo: float, hi: float, m: int) -> np.ndarray:
    x = (freq**2 - 0.5 * (hi + lo)) / (0.5 * (hi - lo))
    return np.cos(np.arange(m)[:, None] * np.arccos(x)[None, :]).mean(axis=1)


def test_exact_dos_is_normalised_over_the_vibrational_modes(packing, exact):
    p, st = packing
    n = p.n - st.n_rattlers
    assert exact.n_modes == 2 * n - 2 == len(exact.eigenfrequencies)
    assert exact.metadata["n_zero_modes"] == 2
    width = np.diff(exact.omega)[0]
    assert np.sum(exact.density) * width == pytest.approx(1.0, abs=1e-12)
    assert exact.eigenfrequencies[0] > 0.01  # translations removed, nothing else near zero


def test_kpm_moments_equal_trace_moments(exact, kpm):
    lo, hi = kpm.bounds
    assert hi > exact.eigenfrequencies[-1] ** 2 > 0.98 * hi  # Lanczos bound, 1 % margin
    ref = _exact_moments(exact.eigenfrequencies, lo, hi, 12)
    assert kpm.moments[0] == 1.0
    z = (kpm.moments[1:12] - ref[1:]) / kpm.moments_stderr[1:12]
    assert np.all(np.abs(z) < 5), z  # statistical accuracy of 64 vectors
    assert np.all(kpm.moments_stderr[1:12] < 0.01)


def test_kpm_density_integrates_to_one(kpm):
    total = np.trapezoid(kpm.density, kpm.omega)
    assert total + kpm.mass_below_zero + kpm.mass_above_grid == pytest.approx(1.0, abs=1e-3)
    assert 0 <= kpm.mass_below_zero < 0.01 and abs(kpm.mass_above_grid) < 0.01


def test_kpm_agrees_with_exact_histogram(exact, kpm):
    # share of modes in 8 coarse frequency bins: KPM (integrated) against the exact counts
    edges = np.linspace(0.0, exact.eigenfrequencies[-1], 9)
    counts = np.histogram(exact.eigenfrequencies, edges)[0] / exact.n_modes
    w = np.linspace(0, edges[-1], 4001)
    lo, hi = kpm.bounds
    dens = 2 * w * kpm_density(kpm.moments, w**2, lo, hi)
    cum = np.concatenate([[0], np.cumsum(0.5 * (dens[1:] + dens[:-1]) * np.diff(w))])
    shares = np.diff(np.interp(edges, w, cum))
    assert np.abs(shares - counts).max() < 0.02, (shares, counts)
    # the same with exact moments: only the Jackson smoothing remains
    exact_mu = _exact_moments(exact.eigenfrequencies, lo, hi, len(kpm.moments))
    dens = 2 * w * kpm_density(exact_mu, w**2, lo, hi)
    cum = np.concatenate([[0], np.cumsum(0.5 * (dens[1:] + dens[:-1]) * np.diff(w))])
    assert np.abs(np.diff(np.interp(edges, w, cum)) - counts).max() < 0.01


def test_jackson_kernel_reproduces_a_delta_of_unit_weight():
    g = jackson_kernel(200)
    assert g[0] == pytest.approx(1.0, abs=1e-14) and np.all(np.diff(g) < 0) and g[-1] > 0
    # a single level at lambda0: mu_k = T_k(x0); the damped density integrates to 1
    lo, hi, lam0 = -1.0, 1.0, 0.3
    mu = np.cos(np.arange(200) * np.arccos(lam0))
    lam = np.linspace(-0.999999, 0.999999, 200001)
    rho = kpm_density(mu, lam, lo, hi)
    assert np.trapezoid(rho, lam) == pytest.approx(1.0, abs=1e-3)
    assert lam[np.argmax(rho)] == pytest.approx(lam0, abs=2e-3)


def test_crystal_spectrum_equals_the_analytic_bands():
    # the eigenvalues of the crystal's D are those of D(k) over the allowed k
    nx, ny = 6, 6
    p = triangular_crystal(nx, ny, spacing=SPACING)
    res = dos(p, method="exact")
    lam = []
    for i in range(nx):
        for j in range(ny):
            lam.extend(np.linalg.eigvalsh(crystal_matrices(p.box.wave_vector(i, j), SPACING)[0]))
    analytic = np.sqrt(np.clip(np.sort(lam)[2:], 0, None))
    assert np.abs(res.eigenfrequencies - analytic).max() < 1e-10
    # band top: the upper edge of the exact DOS, and where the KPM density ends
    top = analytic[-1]
    assert res.omega[-1] + 0.5 * np.diff(res.omega)[0] == pytest.approx(top, rel=1e-8)
    k = dos(p, method="kpm", moments=400, vectors=32)
    above = k.omega > top * 1.03
    assert np.trapezoid(k.density[above], k.omega[above]) < 2e-3
    below = k.omega < top
    assert np.trapezoid(k.density[below], k.omega[below]) > 0.98


# --------------------------------------------------------------------------- command line
def test_cli_dos_writes_csv_and_figure(tmp_path, packing, exact):
    p, _ = packing
    src = tmp_path / "p.xyz"
    write_xyz(src, p)
    out, fig = tmp_path / "dos.csv", tmp_path / "dos.png"
    assert main(["dos", str(src), "--out", str(out), "--method", "exact",
                 "--figure", str(fig)]) == 0
    header, data = _read_csv(out)
    assert "# granular-sound dos: method = exact" in header
    assert np.allclose(data[:, 0], exact.omega, rtol=1e-9)
    assert np.allclose(data[:, 1], exact.density, rtol=1e-9)
    assert fig.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    out2 = tmp_path / "kpm.csv"
    assert main(["dos", str(src), "--out", str(out2), "--method", "kpm", "--moments", "64",
                 "--vectors", "4", "--points", "50"]) == 0
    header, data = _read_csv(out2)
    assert data.shape == (50, 3) and "# granular-sound dos: moments = 64" in header
    assert np.allclose(data[1:, 2], data[1:, 1] / data[1:, 0], rtol=1e-8)


def _read_csv(path):
    lines = path.read_text().splitlines()
    header = [ln for ln in lines if ln.startswith("#")]
    assert lines[len(header)] == "omega,dos,dos_over_omega"
    return header, np.loadtxt(path, delimiter=",", skiprows=len(header) + 1, ndmin=2)


@pytest.mark.parametrize("args", [["--moments", "1"], ["--method", "lanczos"],
                                  ["--vectors", "0"], ["--figure", "x.gif"]])
def test_cli_dos_refuses_bad_options(tmp_path, packing, capsys, args):
    p, _ = packing
    src = tmp_path / "p.xyz"
    write_xyz(src, p)
    out = tmp_path / "dos.csv"
    assert main(["dos", str(src), "--out", str(out), *args]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error:") and "\n" not in err
    assert sorted(x.name for x in tmp_path.iterdir()) == ["p.xyz"]
